"""Mapper configuration: model architecture, losses and training, loaded from TOML.

A config file has the tables ``[model]`` (with ``[model.bev]``), ``[loss]`` and ``[train]``;
every key is optional and unknown keys are errors that name the key.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from simbench.config import ADDED_FIELD, check_choice, check_range, from_dict, load_toml, replace
from simbench.errors import ConfigError
from simbench.roads.patch import BevRange


@dataclass(frozen=True)
class ModelConfig:
    """Architecture.

    head: uncertainty head name from `simbench.uncertainty.HEADS` (det, iid-laplace, iid-gauss,
        blockdiag, lrpd, full).
    num_points: N points per polyline (the head's dimension is 2N).
    rank: R, columns of the low-rank factor (lrpd; others ignore it).
    num_queries: instance queries (the most elements one frame can predict).
    in_channels / raster_height / raster_width: the BEV raster (C, H along x, W along y).
        C is 5 (classes + visibility), or 6 when the data's sensor has the cue channel
        (``[noise.cue]``); 0 follows the training data (resolved by `simbench train mapper`,
        which records the number), and data with other rasters are refused.
    encoder_channels: output channels of the stride-2 stages (3 stages give 1/8 resolution).
    d_model / num_heads / num_layers / dim_feedforward / dropout: the transformer decoder.
    norm: "group" or "batch" normalisation in the encoder.
    proposals: "observation" seeds one query per observed element (its class, its points as
        the query's reference points: a two-stage design whose first stage is the sensor's
        own vector output) and leaves the remaining queries learned, for missed elements;
        "none" is MapTR's design, every query learned and the raster the only input.
    min_std: the physical floor of every head's per-coordinate spread, metres: variances are
        at least min_std² (iid-gauss, lrpd), scales at least min_std (iid-laplace, blockdiag,
        full). Set it to the white noise σ of the data (0.03 m in the built-in scenarios): a
        covariance may not claim a precision the sensor never had.
    factor_bound: |L_ij| <= factor_bound metres for lrpd (L = b·tanh(raw / b)), so the
        low-rank part cannot grow without bound to explain mean errors.
    factor_init: standard deviation (m) of lrpd's initial factor entries (0: L starts at
        ≈ 0, a saddle of the NLL whose gradient in L vanishes there).
    uncertainty_inputs: what the uncertainty head reads per point besides the decoder's point
        features and the point's position. "trunk" (the default): nothing else. "sensor":
        also the point's range from the ego (divided by the BEV radius), the raster's
        visibility mask and its cue channel (the return strength, 0 without a cue channel),
        each max-pooled over 7 × 7 pixels and sampled at the predicted point, the sensor's
        own visibility flag of the point (proposal slots; 0 for learned queries), and the
        query's class probabilities — all stop-gradient, so the trunk is trained as before.
    bev: the metric range the raster covers; point means are produced in it.
    """

    head: str = "lrpd"
    num_points: int = 20
    rank: int = 4
    num_classes: int = 4
    num_queries: int = 50
    in_channels: int = 5
    raster_height: int = 200
    raster_width: int = 100
    encoder_channels: tuple[int, ...] = (32, 48, 64)
    d_model: int = 64
    num_heads: int = 4
    num_layers: int = 2
    dim_feedforward: int = 128
    dropout: float = 0.0
    norm: Literal["group", "batch"] = "group"
    proposals: Literal["observation", "none"] = "observation"
    min_std: float = 0.03
    factor_bound: float = 5.0
    factor_init: float = 0.0
    bev: BevRange = field(default_factory=BevRange)
    uncertainty_inputs: Literal["trunk", "sensor"] = field(default="trunk", metadata=ADDED_FIELD)

    def __post_init__(self) -> None:
        check_range("model.num_points", self.num_points, 2, 200)
        check_range("model.rank", self.rank, 0, 256)
        if self.rank > 2 * self.num_points:  # a rank-R factor of a 2N-dim covariance
            raise ConfigError(
                f"model.rank = {self.rank} exceeds 2 * model.num_points = {2 * self.num_points}"
            )
        check_range("model.num_classes", self.num_classes, 1, 64)
        check_range("model.num_queries", self.num_queries, 1, 1000)
        check_range("model.in_channels", self.in_channels, 0, 64)
        check_range("model.raster_height", self.raster_height, 8, 4096)
        check_range("model.raster_width", self.raster_width, 8, 4096)
        if not self.encoder_channels:
            raise ConfigError("model.encoder_channels must list at least one stage")
        for i, c in enumerate(self.encoder_channels):
            check_range(f"model.encoder_channels[{i}]", c, 1, 4096)
        check_range("model.d_model", self.d_model, 8, 4096)
        check_range("model.num_heads", self.num_heads, 1, 64)
        if self.d_model % self.num_heads:
            raise ConfigError(
                f"model.d_model = {self.d_model} must be divisible by model.num_heads = "
                f"{self.num_heads}"
            )
        if self.d_model % 4:
            raise ConfigError(f"model.d_model = {self.d_model} must be a multiple of 4")
        check_range("model.num_layers", self.num_layers, 1, 32)
        check_range("model.dim_feedforward", self.dim_feedforward, 1, 65536)
        check_range("model.dropout", self.dropout, 0.0, 1.0, hi_open=True)
        check_choice("model.norm", self.norm, ("group", "batch"))
        check_choice("model.proposals", self.proposals, ("observation", "none"))
        check_range("model.min_std", self.min_std, 1e-4, 10.0)
        check_range("model.factor_bound", self.factor_bound, 1e-3, 1e3)
        check_range("model.factor_init", self.factor_init, 0.0, 10.0)
        check_choice("model.uncertainty_inputs", self.uncertainty_inputs, ("trunk", "sensor"))
        # Resolve the head name now so a typo fails at load time, naming the known heads.
        from simbench.models.mapper.heads import head_class

        head_class(self.head)


@dataclass(frozen=True)
class LossConfig:
    """Matching costs and loss weights (MapTR's defaults where they apply).

    focal_alpha / focal_gamma: sigmoid focal loss over classes (no-object = all zeros).
    cost_class / cost_points: Hungarian matching cost weights (points: mean L1 per point in
        coordinates normalised by the BEV range, minimised over equivalent orderings).
    class_weight: focal loss weight.
    nll_weight: weight of the head's NLL per coordinate (probabilistic heads).
    points_weight: weight of MapTR's L1 point loss on normalised coordinates: det's regression
        loss, and for the probabilistic heads the anchor of the mean (0 for pure NLL).
    direction_weight: MapTR's direction loss (1 - cosine between consecutive-point directions).
    nll_gradient: where the NLL's gradient may flow. "faithful" (the default; Stirn & Knowles
        2023): only into the uncertainty head, at a stop-gradient mean and trunk, so the means
        are trained by the point and direction losses alone and a covariance cannot absorb
        mean errors; "detach_mean": into the head and the trunk but not the mean; "full": the
        plain NLL, into everything.
    beta_nll: β of β-NLL (Seitzer et al. 2022): each element's NLL is weighted by the
        stop-gradient geometric mean of its marginal variances to the power β (0 = plain).
    """

    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    cost_class: float = 2.0
    cost_points: float = 5.0
    class_weight: float = 2.0
    nll_weight: float = 1.0
    points_weight: float = 5.0
    direction_weight: float = 0.005
    nll_gradient: Literal["faithful", "detach_mean", "full"] = "faithful"
    beta_nll: float = 0.0

    def __post_init__(self) -> None:
        check_choice("loss.nll_gradient", self.nll_gradient, ("faithful", "detach_mean", "full"))
        check_range("loss.beta_nll", self.beta_nll, 0.0, 1.0)
        check_range("loss.focal_alpha", self.focal_alpha, 0.0, 1.0)
        check_range("loss.focal_gamma", self.focal_gamma, 0.0, 10.0)
        for name in (
            "cost_class",
            "cost_points",
            "class_weight",
            "nll_weight",
            "points_weight",
            "direction_weight",
        ):
            check_range(f"loss.{name}", getattr(self, name), 0.0, 1e4)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation.

    epochs: passes of `frames_per_epoch` sampled frames (0 = the sum of the dataset sizes).
    batch_size: frames per step. lr / weight_decay: AdamW. warmup_steps: linear LR warm-up,
    then cosine decay to `min_lr_ratio * lr` at the last step. grad_clip: max gradient L2 norm.
    kappa_warmup_epochs: epochs with kappa = 0 (diagonal only), then a linear ramp to 1 over
    kappa_ramp_epochs. checkpoint_every: steps between checkpoints (0 = at epoch ends only);
    keep_checkpoints: how many recent checkpoints to keep. num_threads: torch intra-op threads
    (0 = leave torch's default). grad_clip_uncertainty: a separate max gradient norm for the
    uncertainty head's parameters (0 = one clip shared with the rest), so that the NLL's large
    gradients cannot scale away the mean's.
    """

    epochs: int = 30
    frames_per_epoch: int = 0
    batch_size: int = 8
    lr: float = 6e-4
    weight_decay: float = 0.01
    warmup_steps: int = 100
    min_lr_ratio: float = 0.01
    grad_clip: float = 35.0
    grad_clip_uncertainty: float = 35.0
    kappa_warmup_epochs: float = 0.0
    kappa_ramp_epochs: float = 0.0
    checkpoint_every: int = 0
    keep_checkpoints: int = 2
    num_workers: int = 0
    num_threads: int = 0

    def __post_init__(self) -> None:
        check_range("train.epochs", self.epochs, 1, 100_000)
        check_range("train.frames_per_epoch", self.frames_per_epoch, 0, 100_000_000)
        check_range("train.batch_size", self.batch_size, 1, 65536)
        check_range("train.lr", self.lr, 0.0, 1.0, lo_open=True)
        check_range("train.weight_decay", self.weight_decay, 0.0, 10.0)
        check_range("train.warmup_steps", self.warmup_steps, 0, 10_000_000)
        check_range("train.min_lr_ratio", self.min_lr_ratio, 0.0, 1.0)
        check_range("train.grad_clip", self.grad_clip, 0.0, 1e6, lo_open=True)
        check_range("train.grad_clip_uncertainty", self.grad_clip_uncertainty, 0.0, 1e6)
        check_range("train.kappa_warmup_epochs", self.kappa_warmup_epochs, 0.0, 1e5)
        check_range("train.kappa_ramp_epochs", self.kappa_ramp_epochs, 0.0, 1e5)
        check_range("train.checkpoint_every", self.checkpoint_every, 0, 100_000_000)
        check_range("train.keep_checkpoints", self.keep_checkpoints, 1, 1000)
        check_range("train.num_workers", self.num_workers, 0, 256)
        check_range("train.num_threads", self.num_threads, 0, 1024)


@dataclass(frozen=True)
class MapperConfig:
    """The whole mapper config: ``[model]``, ``[loss]``, ``[train]``."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


def check_raster_channels(model: ModelConfig, channels: int, source: str) -> None:
    """Refuse data whose rasters have `channels` channels for a mapper built for others
    (`source` names the data in the one-line error)."""
    if model.in_channels != channels:
        raise ConfigError(
            f"{source} has {_channels(channels)} rasters but the mapper reads "
            f"{_channels(model.in_channels)} ones (model.in_channels = {model.in_channels}); "
            "use data made with the mapper's sensor ([noise.cue] on or off)"
        )


def follow_raster_channels(
    config: MapperConfig, channels: Sequence[int], sources: Sequence[str]
) -> MapperConfig:
    """`config` with ``model.in_channels = 0`` resolved to the training data's raster channels
    (one number per dataset; they must agree), else checked against every dataset."""
    if config.model.in_channels == 0 and channels:
        first = channels[0]
        for c, src in zip(channels, sources):
            if c != first:
                raise ConfigError(
                    f"model.in_channels = 0 follows the data, but {sources[0]} has "
                    f"{_channels(first)} rasters and {src} {_channels(c)} ones; train on data "
                    "of one sensor"
                )
        return replace(config, model=replace(config.model, in_channels=first))
    for c, src in zip(channels, sources):
        check_raster_channels(config.model, c, src)
    return config


def _channels(c: int) -> str:
    return f"{c}-channel" + (" (with the sensor cue)" if c == 6 else "")


def mapper_config_from_dict(data: dict[str, Any]) -> MapperConfig:
    return from_dict(MapperConfig, data)


def load_mapper_config(path: str | Path) -> MapperConfig:
    """Load and validate a mapper TOML config (e.g. ``models/mapper-lrpd.toml``)."""
    return mapper_config_from_dict(load_toml(path))


__all__ = [
    "LossConfig",
    "MapperConfig",
    "ModelConfig",
    "TrainConfig",
    "check_raster_channels",
    "follow_raster_channels",
    "load_mapper_config",
    "mapper_config_from_dict",
]
