"""MapTR-style set-prediction mapper: BEV raster -> polylines with class scores and uncertainty.

Architecture:

- **Encoder**: stride-2 conv stages (conv-norm-ReLU, then a residual conv-norm-ReLU), three
  stages for a 1/8 feature map and a 1x1 projection to `d_model`.
- **Hierarchical queries** (MapTR): query_ij = inst_i + pt_j for instance i and point j, both
  a content and a positional part; every point query carries a reference point in the BEV.
- **Proposals from the sensor** (``model.proposals = "observation"``, two-stage queries as in
  MapTRv2/Deformable DETR, whose first stage here is the sensor's own vector output): query
  slot m < M is seeded by observed element m — its content from an embedding of the element's
  class, points and visibility, its reference points at the observed points, its class
  logits offset towards the observed class — and the other slots keep their learned queries
  (for elements the sensor missed). With zero refinement at initialisation the mapper starts
  as the observation itself and learns what to change; without proposals (``"none"``, MapTR's
  design) it must rediscover every element from the raster, which the small CPU models do
  not manage (docs/mapping.md).
- **Decoder** (MapTRv2's decoupled self-attention, MapTR's deformable cross-attention at one
  scale): per layer, self-attention across instances (per point index), self-attention
  across the points of an instance, cross-attention that samples the BEV feature map around
  each point query's reference point (`PointSamplingAttention`), an FFN. Queries carry the
  2-D sine embedding of their reference point's normalised BEV position as their position
  (DAB-DETR); each layer refines the
  reference points (inverse-sigmoid offsets, detached between layers as in Deformable DETR).
- **Heads**: class logits (sigmoid focal, no-object = all classes off) on the instance's pooled
  point features; point means = the final reference points mapped to metres; the uncertainty
  head's raw parameters from the instance's point features and the (stop-gradient) positions
  of its points — the noise grows with range — (each point contributes through a small
  per-point projection, so per-point scales and low-rank factors can both be local). With
  ``model.uncertainty_inputs = "sensor"`` each point's projection also reads its range, the
  raster's visibility and cue (return strength) around it, the sensor's visibility flag and
  the query's class probabilities (`simbench.models.mapper.sensor_inputs`), all
  stop-gradient.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from simbench.errors import ConfigError, DataError
from simbench.models.mapper.config import ModelConfig
from simbench.models.mapper.heads import distribution, num_extra
from simbench.models.mapper.sensor_inputs import (
    evidence_maps,
    num_sensor_features,
    seen_flags,
    sensor_features,
)

_UNC_POINT_CHANNELS = 8  # per-point channels fed to the uncertainty head
_CLASS_PRIOR = 5.0  # initial logit offset of a proposal's observed class (focal prior -4.6)


@dataclass
class Proposals:
    """Observed elements that seed the first query slots (the sensor's vector output).

    classes: (B, M) int64 observed class, −1 where padded.
    points: (B, M, N, 2) float, metres, ego frame.
    visible: (B, M, N) bool, the points the sensor saw.
    mask: (B, M) bool, True for real elements.
    """

    classes: torch.Tensor
    points: torch.Tensor
    visible: torch.Tensor
    mask: torch.Tensor

    @classmethod
    def from_batch(cls, batch: dict) -> Proposals:
        """The proposals of a `collate_keyframes` batch (its ``obs_*`` entries)."""
        return cls(
            batch["obs_classes"], batch["obs_points"], batch["obs_visible"], batch["obs_mask"]
        )

    def to(self, device: torch.device | str) -> Proposals:
        return Proposals(
            *(t.to(device) for t in (self.classes, self.points, self.visible, self.mask))
        )


@dataclass
class MapperOutput:
    """One decoder layer's predictions for a batch.

    logits: (B, Q, C) class logits (sigmoid, no softmax).
    points_norm: (B, Q, N, 2) point means normalised to [0, 1] over the BEV range (x, y).
    points: (B, Q, N, 2) point means, metres, ego frame.
    extra: (B, Q, E) the uncertainty head's raw parameters besides the mean.
    features: (B, Q, N, d) the decoder's point features the heads read (None once detached
        from the model, e.g. after `iterate_outputs`).
    sensor: (B, Q, N, 4 + C) the stop-gradient per-point sensor features the uncertainty
        head read (`simbench.models.mapper.sensor_inputs`); None unless
        ``uncertainty_inputs = "sensor"``.
    """

    logits: torch.Tensor
    points_norm: torch.Tensor
    points: torch.Tensor
    extra: torch.Tensor
    features: torch.Tensor | None = None
    sensor: torch.Tensor | None = None

    @property
    def mean(self) -> torch.Tensor:
        """(B, Q, 2N) flattened point means, metres."""
        return self.points.flatten(-2)


def sine_embed(coords: torch.Tensor, dim: int, temperature: float = 10000.0) -> torch.Tensor:
    """Sine embedding of normalised 2-D positions: coords (..., 2) in [0, 1] -> (..., dim).

    The first half of the channels encodes x, the second y (sin/cos interleaved), at the
    wavelengths of DETR's positional encoding, scaled by 2*pi.
    """
    half = dim // 2
    i = torch.arange(half // 2, dtype=coords.dtype, device=coords.device)
    freq = temperature ** (2 * i / half)
    angles = coords[..., :, None] * (2 * math.pi) / freq  # (..., 2, half/2)
    emb = torch.stack([angles.sin(), angles.cos()], dim=-1).flatten(-2)  # (..., 2, half)
    return emb.flatten(-2)


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    return nn.GroupNorm(math.gcd(8, channels), channels)


class _Stage(nn.Module):
    """Stride-2 conv-norm-ReLU, then a residual conv-norm-ReLU."""

    def __init__(self, c_in: int, c_out: int, norm: str) -> None:
        super().__init__()
        self.down = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False),
            _norm(norm, c_out),
            nn.ReLU(inplace=True),
        )
        self.conv = nn.Sequential(
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False), _norm(norm, c_out)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.down(x)
        return torch.relu(x + self.conv(x))


class BevEncoder(nn.Module):
    """raster (B, C_in, H, W) -> feature map (B, d_model, H/2^S, W/2^S).

    The map carries no positional encoding: the decoder samples it at known positions, and
    adding one would let the sampled values say where they are instead of what is there.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        chans = (cfg.in_channels, *cfg.encoder_channels)
        self.stages = nn.Sequential(*(_Stage(a, b, cfg.norm) for a, b in itertools.pairwise(chans)))
        self.proj = nn.Conv2d(chans[-1], cfg.d_model, 1)
        self.d_model = cfg.d_model

    def forward(self, raster: torch.Tensor) -> torch.Tensor:
        return self.proj(self.stages(raster))


class PointSamplingAttention(nn.Module):
    """Single-scale deformable attention (Deformable DETR, as in MapTR's decoder).

    Each query reads the BEV feature map at `samples` points per head around its reference
    point, at offsets and with softmax weights predicted from the query, by bilinear
    interpolation (`grid_sample`). Cost O(queries · heads · samples), independent of the
    map size, and every query sees the evidence under its own reference point.
    """

    def __init__(self, d: int, heads: int, samples: int = 4) -> None:
        super().__init__()
        self.heads, self.samples = heads, samples
        self.offsets = nn.Linear(d, heads * samples * 2)
        self.weights = nn.Linear(d, heads * samples)
        self.value = nn.Conv2d(d, d, 1)
        self.out = nn.Linear(d, d)
        # Start with each head sampling a ray of 1..samples cells from the reference, heads in
        # different directions (Deformable DETR's initialisation).
        nn.init.zeros_(self.offsets.weight)
        angle = torch.arange(heads) * (2 * math.pi / heads)
        ring = (
            torch.stack([angle.cos(), angle.sin()], -1)[:, None]
            * torch.arange(1, samples + 1)[None, :, None].float()
        )
        with torch.no_grad():
            self.offsets.bias.copy_(ring.flatten())
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    def forward(self, query: torch.Tensor, ref: torch.Tensor, fmap: torch.Tensor) -> torch.Tensor:
        """query (B, L, d); ref (B, L, 2) normalised (x, y) in [0, 1]; fmap (B, d, H, W)."""
        b, n_q, d = query.shape
        h, s = self.heads, self.samples
        _, _, fh, fw = fmap.shape
        value = self.value(fmap).reshape(b * h, d // h, fh, fw)
        # Offsets are in feature cells; grid_sample wants (col, row) in [-1, 1]: column 0 is
        # y = y_max and row 0 is x = x_max, so both axes are flipped.
        off = self.offsets(query).reshape(b, n_q, h, s, 2)
        scale = torch.tensor([2.0 / fh, 2.0 / fw], dtype=query.dtype, device=query.device)
        centre = 1 - 2 * ref  # (B, L, 2): (row, col) in [-1, 1]
        loc = centre[:, :, None, None] + off * scale  # (B, L, h, s, 2) as (row, col)
        grid = loc.flip(-1).permute(0, 2, 1, 3, 4).reshape(b * h, n_q, s, 2)
        sampled = F.grid_sample(
            value, grid, mode="bilinear", padding_mode="zeros", align_corners=False
        )
        attn = self.weights(query).reshape(b, n_q, h, s).softmax(-1)
        attn = attn.permute(0, 2, 1, 3).reshape(b * h, 1, n_q, s)
        mixed = (sampled * attn).sum(-1)  # (B*h, d/h, L)
        return self.out(mixed.reshape(b, d, n_q).transpose(1, 2))


class DecoderLayer(nn.Module):
    """Decoupled self-attention (instances, then points) + point-sampling cross-attention + FFN,
    post-norm."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float) -> None:
        super().__init__()
        self.inst_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.pt_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.cross_attn = PointSamplingAttention(d, heads)
        self.ffn = nn.Sequential(
            nn.Linear(d, ff), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(ff, d)
        )
        self.norms = nn.ModuleList(nn.LayerNorm(d) for _ in range(4))
        self.drop = nn.Dropout(dropout)

    def forward(
        self, x: torch.Tensor, pos: torch.Tensor, ref: torch.Tensor, fmap: torch.Tensor
    ) -> torch.Tensor:
        """x, pos: (B, Q, N, d); ref: (B, Q, N, 2) normalised; fmap: (B, d, H', W').

        Returns (B, Q, N, d).
        """
        b, q, n, d = x.shape
        # Across instances, one attention per point index.
        xi = x.transpose(1, 2).reshape(b * n, q, d)
        pi = pos.transpose(1, 2).reshape(b * n, q, d)
        h = self.inst_attn(xi + pi, xi + pi, xi, need_weights=False)[0]
        xi = self.norms[0](xi + self.drop(h))
        x = xi.reshape(b, n, q, d).transpose(1, 2)
        # Across the points of one instance.
        xp = x.reshape(b * q, n, d)
        pp = pos.reshape(b * q, n, d)
        h = self.pt_attn(xp + pp, xp + pp, xp, need_weights=False)[0]
        xp = self.norms[1](xp + self.drop(h))
        # Every point query reads the BEV features around its reference point.
        xc = xp.reshape(b, q * n, d)
        pc = pos.reshape(b, q * n, d)
        h = self.cross_attn(xc + pc, ref.reshape(b, q * n, 2), fmap)
        xc = self.norms[2](xc + self.drop(h))
        xc = self.norms[3](xc + self.drop(self.ffn(xc)))
        return xc.reshape(b, q, n, d)


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(d_in, d_hidden), nn.ReLU(inplace=True), nn.Linear(d_hidden, d_out)
    )


def _inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    x = x.clamp(eps, 1 - eps)
    return torch.log(x / (1 - x))


class Mapper(nn.Module):
    """BEV raster -> per-query class logits, point means and uncertainty parameters.

    forward(raster (B, C_in, H, W) float in [0, 1]) -> list of `MapperOutput`, one per decoder
    layer (the last is the prediction; earlier ones feed auxiliary losses).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.in_channels == 0:
            raise ConfigError(
                "model.in_channels = 0 (follow the data) is resolved from the training data by "
                "`simbench train mapper`; a mapper is built with its number of raster channels"
            )
        self.cfg = cfg
        d, n, q = cfg.d_model, cfg.num_points, cfg.num_queries
        self.encoder = BevEncoder(cfg)
        self.inst_content = nn.Parameter(torch.randn(q, d) * 0.02)
        self.pt_content = nn.Parameter(torch.randn(n, d) * 0.02)
        # Initial reference points (inverse-sigmoid space): instances spread over the central
        # 80 % of the BEV in each axis, points along a short segment.
        self.inst_ref = nn.Parameter(_inverse_sigmoid(torch.rand(q, 2) * 0.8 + 0.1))
        self.pt_ref = nn.Parameter(torch.linspace(-0.3, 0.3, n)[:, None].repeat(1, 2))
        self.query_pos = _mlp(d, d, d)
        self.layers = nn.ModuleList(
            DecoderLayer(d, cfg.num_heads, cfg.dim_feedforward, cfg.dropout)
            for _ in range(cfg.num_layers)
        )
        self.ref_update = nn.ModuleList(_mlp(d, d, 2) for _ in range(cfg.num_layers))
        for mlp in self.ref_update:
            nn.init.zeros_(mlp[-1].weight)
            nn.init.zeros_(mlp[-1].bias)
        self.cls_head = nn.Linear(d, cfg.num_classes)
        nn.init.constant_(self.cls_head.bias, -math.log((1 - 0.01) / 0.01))  # focal prior
        if cfg.proposals == "observation":
            c = cfg.num_classes
            self.prop_inst = _mlp(c + 3 * n, d, d)
            self.prop_point = _mlp(3, d, d)
            self.prop_class = nn.Parameter(torch.full((c,), _CLASS_PRIOR))
        self.n_extra = num_extra(cfg.head, n, cfg.rank)
        sensor = cfg.uncertainty_inputs == "sensor"
        self.n_sensor = num_sensor_features(cfg.num_classes) if sensor else 0
        if self.n_extra > 0:
            self.unc_point = nn.Linear(d + 2 + self.n_sensor, _UNC_POINT_CHANNELS)
            self.unc_head = _mlp(n * _UNC_POINT_CHANNELS + d, d, self.n_extra)
            # Start near zero raw parameters (unit scales, no low-rank part) ...
            nn.init.normal_(self.unc_head[-1].weight, std=1e-3)
            nn.init.zeros_(self.unc_head[-1].bias)
            if cfg.head == "lrpd" and cfg.factor_init > 0:
                # ... or with a random factor, away from the NLL's saddle at L = 0.
                with torch.no_grad():
                    self.unc_head[-1].bias[2 * n :].normal_(0.0, cfg.factor_init)
        lo = torch.tensor([cfg.bev.x_min, cfg.bev.y_min])
        size = torch.tensor(cfg.bev.size)
        self.register_buffer("bev_lo", lo, persistent=False)
        self.register_buffer("bev_size", size, persistent=False)

    def to_metres(self, points_norm: torch.Tensor) -> torch.Tensor:
        """Normalised (..., 2) in [0, 1] -> metres in the ego frame."""
        return self.bev_lo.to(points_norm.device) + points_norm * self.bev_size.to(
            points_norm.device
        )

    def to_normalised(self, points: torch.Tensor) -> torch.Tensor:
        """Metres (..., 2) -> coordinates normalised by the BEV range."""
        return (points - self.bev_lo.to(points.device)) / self.bev_size.to(points.device)

    @property
    def uses_proposals(self) -> bool:
        return self.cfg.proposals == "observation"

    def forward_batch(self, batch: dict, every_layer: bool = True) -> list[MapperOutput]:
        """`forward` on a `collate_keyframes` batch: its raster and, when this mapper uses
        them, its observation proposals (on the raster's device)."""
        raster = batch["raster"]
        props = Proposals.from_batch(batch).to(raster.device) if self.uses_proposals else None
        return self(raster, props, every_layer)

    def uncertainty_parameters(self) -> list[nn.Parameter]:
        """The parameters of the uncertainty head (empty for det)."""
        if self.n_extra == 0:
            return []
        return [*self.unc_point.parameters(), *self.unc_head.parameters()]

    def forward(
        self,
        raster: torch.Tensor,
        proposals: Proposals | None = None,
        every_layer: bool = True,
    ) -> list[MapperOutput]:
        """raster (B, C_in, H, W); proposals: the observed elements (required when the config
        says ``proposals = "observation"``, ignored otherwise). One output per decoder layer
        (the loss supervises each), or with ``every_layer=False`` the last alone — the same
        numbers, without the heads of the layers before it (inference reads only the last;
        the heads feed no later layer)."""
        if raster.ndim != 4 or raster.shape[1] != self.cfg.in_channels:
            raise DataError(
                f"mapper expects rasters (B, {self.cfg.in_channels}, H, W), got "
                f"{tuple(raster.shape)}; a sensor with the cue channel ([noise.cue]) gives 6 "
                "channels, one without it 5: use the mapper's sensor"
            )
        b = raster.shape[0]
        fmap = self.encoder(raster)
        evidence = evidence_maps(raster) if self.n_sensor else None
        x = (self.inst_content[:, None] + self.pt_content[None]).expand(b, -1, -1, -1)
        ref_logit = self.inst_ref[:, None] + self.pt_ref[None]  # (Q, N, 2), inverse-sigmoid space
        ref = torch.sigmoid(ref_logit).expand(b, -1, -1, -1)
        class_prior = None
        if self.uses_proposals:
            if proposals is None:
                raise DataError(
                    "this mapper seeds its queries from the observation: pass proposals"
                )
            x, ref, class_prior = self._seed(x, ref, proposals)
        seen = None
        if self.n_sensor:
            visible = None if proposals is None else proposals.visible & proposals.mask[..., None]
            seen = seen_flags(visible, b, self.cfg.num_queries, self.cfg.num_points, x)
        outputs = []
        last = len(self.layers) - 1
        for i, (layer, update) in enumerate(zip(self.layers, self.ref_update)):
            pos = self.query_pos(sine_embed(ref, self.cfg.d_model))
            x = layer(x, pos, ref, fmap)
            new_ref = torch.sigmoid(_inverse_sigmoid(ref) + update(x))
            if every_layer or i == last:
                outputs.append(self._heads(x, new_ref, class_prior, evidence, seen))
            ref = new_ref.detach()
        return outputs

    def _seed(
        self, x: torch.Tensor, ref: torch.Tensor, prop: Proposals
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Replace the first min(M, Q) query slots of every frame by its observed elements.

        Returns the queries (B, Q, N, d), reference points (B, Q, N, 2) and class-logit offsets
        (B, Q, C). Observed elements beyond Q are dropped (Q should cover the densest frame).
        """
        b, q, n, _ = x.shape
        m = min(prop.classes.shape[1], q)
        if m == 0:
            return x, ref, x.new_zeros(b, q, self.cfg.num_classes)
        if prop.points.shape[2] != n:
            raise DataError(
                f"the observation has {prop.points.shape[2]} points per element but the mapper "
                f"predicts {n} (model.num_points)"
            )
        mask = prop.mask[:, :m]
        onehot = F.one_hot(prop.classes[:, :m].clamp_min(0), self.cfg.num_classes).to(x.dtype)
        onehot = onehot * mask[..., None]
        pts = self.to_normalised(prop.points[:, :m].to(x.dtype)).clamp(1e-3, 1 - 1e-3)
        vis = prop.visible[:, :m].to(x.dtype)[..., None]
        per_point = torch.cat([pts, vis], dim=-1)  # (B, m, N, 3)
        inst = self.prop_inst(torch.cat([onehot, per_point.flatten(2)], dim=-1))
        seeded = inst[:, :, None] + self.prop_point(per_point) + self.pt_content
        sel = mask[..., None, None]
        x = torch.cat([torch.where(sel, seeded, x[:, :m]), x[:, m:]], dim=1)
        ref = torch.cat([torch.where(sel, pts, ref[:, :m]), ref[:, m:]], dim=1)
        prior = x.new_zeros(b, q, self.cfg.num_classes)
        prior[:, :m] = onehot * self.prop_class
        return x, ref, prior

    def _heads(
        self,
        x: torch.Tensor,
        points_norm: torch.Tensor,
        class_prior: torch.Tensor | None,
        evidence: torch.Tensor | None = None,
        seen: torch.Tensor | None = None,
    ) -> MapperOutput:
        pooled = x.mean(dim=2)
        logits = self.cls_head(pooled)
        if class_prior is not None:
            logits = logits + class_prior
        sensor = None
        if self.n_sensor:
            assert evidence is not None and seen is not None
            sensor = self.sensor_features(points_norm, logits, evidence, seen)
        extra = self.uncertainty_raw(x, points_norm, sensor)
        return MapperOutput(logits, points_norm, self.to_metres(points_norm), extra, x, sensor)

    def sensor_features(
        self,
        points_norm: torch.Tensor,
        logits: torch.Tensor,
        evidence: torch.Tensor,
        seen: torch.Tensor,
    ) -> torch.Tensor:
        """`simbench.models.mapper.sensor_inputs.sensor_features` in this mapper's BEV."""
        p = points_norm.detach()
        rng = self.to_metres(p).norm(dim=-1, keepdim=True) / float(self.cfg.bev.radius)
        return sensor_features(p, rng, logits, evidence, seen)

    def uncertainty_raw(
        self, x: torch.Tensor, points_norm: torch.Tensor, sensor: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The uncertainty head's raw parameters (B, Q, E) from point features x (B, Q, N, d)
        and the normalised point means (B, Q, N, 2), read at a stop-gradient position, and
        (``uncertainty_inputs = "sensor"``) the per-point `sensor` features (B, Q, N, 4 + C)."""
        if self.n_extra == 0:
            return x.new_zeros(*x.shape[:2], 0)
        inputs = [x, points_norm.detach()]
        if self.n_sensor:
            if sensor is None:
                raise DataError("this mapper's uncertainty head reads the sensor features")
            inputs.append(sensor.detach())
        per_point = self.unc_point(torch.cat(inputs, dim=-1)).flatten(2)
        return self.unc_head(torch.cat([per_point, x.mean(dim=2)], dim=-1))

    def distribution(self, out: MapperOutput, kappa: float = 1.0):
        """The uncertainty head's distribution over each query's flattened polyline (2N)."""
        return self.density(out.mean, out.extra, kappa)

    def density(self, mean: torch.Tensor, extra: torch.Tensor, kappa: float = 1.0):
        """The head's distribution for means (..., 2N) m and raw parameters (..., E), with
        this mapper's floor and factor bound."""
        return distribution(
            self.cfg.head,
            mean,
            extra,
            self.cfg.rank,
            kappa,
            min_std=self.cfg.min_std,
            factor_bound=self.cfg.factor_bound,
        )


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


__all__ = [
    "BevEncoder",
    "DecoderLayer",
    "Mapper",
    "MapperOutput",
    "PointSamplingAttention",
    "Proposals",
    "count_parameters",
    "sine_embed",
]
