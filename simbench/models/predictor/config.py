"""Configuration of the HiVT-style predictor."""

from __future__ import annotations

from dataclasses import dataclass, field

from simbench.config import ADDED_FIELD, check_choice, check_range
from simbench.errors import ConfigError

MAP_UNCERTAINTY = ("none", "diag", "full2x2", "lowrank", "invariant", "correlations")
MAP_ENCODERS = ("pooled", "segments")
# What each encoder can read: the pooled encoder rotates raw features into agent frames, the
# segment encoder reads the rotation-invariant covariance features of `map_features`.
_ENCODER_UNCERTAINTY = {
    "pooled": ("none", "diag", "full2x2", "lowrank"),
    "segments": ("none", "invariant", "correlations"),
}
CONFIDENCE_MODES = ("film", "concat", "none")
# How an element's covariance can take its influence away (`gate`): not at all, or by its
# precision — a log-gate on its agent–map attention logit that tends to −∞ as Σ grows.
MAP_GATES = ("none", "precision", "precision-tail")


@dataclass(frozen=True)
class PredictorConfig:
    """HiVT-style predictor.

    embed_dim: D, width of every embedding (HiVT-64 uses 64).
    num_heads: attention heads. temporal_layers / global_layers: transformer depths (HiVT-64
        has 4 / 3; 3 temporal layers keep a 30-agent forward under 20 ms on one CPU core).
    num_modes: K mixture components. history_steps / future_steps: 10 Hz steps (20 / 30:
        the current state plus 2 s of history, 3 s of future).
    local_radius: metres; agents and map points farther than this from an agent are masked
        out of its local attention.
    map_rank: R, rank of the map low-rank factors carried per point (features 5 + 2R); an
        LRPD mapper's export must have exactly this rank (6, the default mapper's).
    map_uncertainty: which map uncertainty enters the point features: "none" (means only),
        "diag" (σ²x, σ²y), "full2x2" (plus the x–y covariance), "lowrank" (plus l_x, l_y) —
        these with the pooled encoder; "invariant" (the gauge- and rotation-invariant
        features of `map_features`: tangent/normal deviations and neighbour correlations)
        with the segment encoder; "correlations" (only the four scale-free ones of those:
        ρ_tn and the neighbour correlations — with a precision gate carrying the scale, the
        element tokens then do not change when Σ is scaled).
    map_encoder: "pooled" (one linear layer per point, max over points: the first version,
        which loses the order of the points) or "segments" (HiVT-style: per point its
        position, the vector to the next point and its index along the element, in the
        agent's frame, through a two-layer MLP before the max over points).
    confidence: how the element's class confidence enters: FiLM, concatenation, or not.
    map_embed_dim: D_e, width of the map point embedding (128 in the paper).
    lane_anchor: give each agent its lane-following path at its speed (`anchors`), read off
        the map, which every decoder mode may follow through a learned gate.
    map_gate: "none", or "precision" (`gate`): each element's agent–map attention logit gets
        log g = −u, u a learned precision-weighted mean of its points' tangent and normal
        variances, so an element whose Σ grows loses its influence (g → 0), a certain one
        (Σ = 0) keeps it exactly; the forecast mixes the forecasts with and without the lane
        anchor by the mean gate w of the lines it follows. With every element gated out the
        network is its own no-map path.
        "precision-tail": log g = −p·log(1 + u), heavy-tailed (the first version).
    map_dropout: probability that a training keyframe is shown without its map (no elements,
        no anchors), so that the network's no-map path — where a precision gate takes it as
        Σ grows — is trained too; 0 in evaluation always.
    map_samples: K > 0 — the segment encoder embeds K draws of each element from N(μ, Σ)
        (its low-rank factor and per-point residual marginals) and averages their embeddings
        (a sample-based, gauge-free encoding of the uncertainty); 0: the means only.
    max_agents: agents per scene given to the model — the ego and its nearest neighbours
        with a valid current state (agent–agent attention costs O(A² T)).
    """

    embed_dim: int = 64
    num_heads: int = 8
    temporal_layers: int = 3
    global_layers: int = 3
    num_modes: int = 6
    history_steps: int = 20
    future_steps: int = 30
    local_radius: float = 50.0
    map_rank: int = 6
    map_uncertainty: str = "lowrank"
    confidence: str = "film"
    map_embed_dim: int = 128
    map_encoder: str = "pooled"
    lane_anchor: bool = False
    # added after the reference predictors were made: left out of their recipes at defaults
    map_gate: str = field(default="none", metadata=ADDED_FIELD)
    map_dropout: float = field(default=0.0, metadata=ADDED_FIELD)
    map_samples: int = field(default=0, metadata=ADDED_FIELD)
    dropout: float = 0.1
    max_agents: int = 32

    def __post_init__(self) -> None:
        check_range("predictor.embed_dim", self.embed_dim, 8, 1024)
        check_range("predictor.num_heads", self.num_heads, 1, 64)
        if self.embed_dim % self.num_heads:
            raise ConfigError(
                f"predictor.embed_dim ({self.embed_dim}) must be divisible by "
                f"predictor.num_heads ({self.num_heads})"
            )
        check_range("predictor.temporal_layers", self.temporal_layers, 1, 16)
        check_range("predictor.global_layers", self.global_layers, 0, 16)
        check_range("predictor.num_modes", self.num_modes, 1, 64)
        check_range("predictor.history_steps", self.history_steps, 1, 200)
        check_range("predictor.future_steps", self.future_steps, 1, 200)
        check_range("predictor.local_radius", self.local_radius, 0.0, 1000.0, lo_open=True)
        check_range("predictor.map_rank", self.map_rank, 0, 256)
        check_choice("predictor.map_uncertainty", self.map_uncertainty, MAP_UNCERTAINTY)
        check_choice("predictor.confidence", self.confidence, CONFIDENCE_MODES)
        check_choice("predictor.map_encoder", self.map_encoder, MAP_ENCODERS)
        allowed = _ENCODER_UNCERTAINTY[self.map_encoder]
        if self.map_uncertainty not in allowed:
            raise ConfigError(
                f"predictor.map_uncertainty = {self.map_uncertainty!r} does not work with "
                f"predictor.map_encoder = {self.map_encoder!r}; allowed: {', '.join(allowed)}"
            )
        check_range("predictor.map_embed_dim", self.map_embed_dim, 8, 1024)
        check_choice("predictor.map_gate", self.map_gate, MAP_GATES)
        check_range("predictor.map_dropout", self.map_dropout, 0.0, 1.0, hi_open=True)
        check_range("predictor.map_samples", self.map_samples, 0, 64)
        if self.map_samples and self.map_encoder != "segments":
            raise ConfigError(
                f"predictor.map_samples = {self.map_samples} needs predictor.map_encoder = "
                f"'segments' (got {self.map_encoder!r}); 0 keeps the means only"
            )
        check_range("predictor.dropout", self.dropout, 0.0, 0.9)
        check_range("predictor.max_agents", self.max_agents, 1, 1024)

    @property
    def reads_invariant(self) -> bool:
        """Whether the model reads the invariant features (`map_features`) of its maps."""
        return self.map_uncertainty in ("invariant", "correlations")

    @property
    def point_feature_dim(self) -> int:
        """Per map point: [μx, μy, σ²x, σ²y, σxy, l_x (R), l_y (R)] — 5 + 2R."""
        return 5 + 2 * self.map_rank
