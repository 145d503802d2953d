"""The `[noise]` table of a scenario: frozen, validated configuration of the corruptor.

Parse with ``from_dict(NoiseConfig, scenario.noise, "noise")``. Every component has an
``enabled`` switch; a disabled component contributes nothing whatever its amplitudes.
Out-of-range values raise `ConfigError` naming the key, e.g. ``noise.along_line.length_scale``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from simbench.config import check_choice, check_range
from simbench.errors import ConfigError
from simbench.perception.kernels import KERNELS
from simbench.roads.types import MapClass

NUM_CLASSES = len(MapClass)


@dataclass(frozen=True)
class WhiteNoise:
    """Component 1: iid Gaussian noise, `sigma` metres per coordinate."""

    enabled: bool = True
    sigma: float = 0.05

    def __post_init__(self) -> None:
        check_range("noise.white.sigma", self.sigma, 0.0, 100.0)


@dataclass(frozen=True)
class AlongLineNoise:
    """Component 2: a Gaussian process over arclength, normal and tangent to the line.

    kernel: a name registered in `simbench.perception.kernels.KERNELS`.
    length_scale: ℓ, metres; 0 gives iid points, ℓ much longer than the line a rigid shift.
    sigma_normal0 / sigma_tangent0: amplitude at the ego, metres.
    sigma_normal1 / sigma_tangent1: growth per metre of range d: σ(d) = σ0 + σ1·d.
    """

    enabled: bool = True
    kernel: str = "rbf"
    length_scale: float = 10.0
    sigma_normal0: float = 0.1
    sigma_normal1: float = 0.005
    sigma_tangent0: float = 0.05
    sigma_tangent1: float = 0.0025

    def __post_init__(self) -> None:
        check_choice("noise.along_line.kernel", self.kernel, KERNELS.names())
        check_range("noise.along_line.length_scale", self.length_scale, 0.0, 10_000.0)
        for name in ("sigma_normal0", "sigma_tangent0"):
            check_range(f"noise.along_line.{name}", getattr(self, name), 0.0, 100.0)
        for name in ("sigma_normal1", "sigma_tangent1"):
            check_range(f"noise.along_line.{name}", getattr(self, name), 0.0, 10.0)


@dataclass(frozen=True)
class RigidNoise:
    """Component 3: a per-frame pose/calibration error shared by every element.

    sigma_yaw: radians, a rotation about the ego origin; sigma_x / sigma_y: metres.
    """

    enabled: bool = False
    sigma_yaw: float = 0.005
    sigma_x: float = 0.1
    sigma_y: float = 0.1

    def __post_init__(self) -> None:
        check_range("noise.rigid.sigma_yaw", self.sigma_yaw, 0.0, 0.5)
        check_range("noise.rigid.sigma_x", self.sigma_x, 0.0, 100.0)
        check_range("noise.rigid.sigma_y", self.sigma_y, 0.0, 100.0)


@dataclass(frozen=True)
class TemporalNoise:
    """Component 4: AR(1) evolution of the along-line field and the rigid error, rho per frame."""

    enabled: bool = False
    rho: float = 0.8

    def __post_init__(self) -> None:
        check_range("noise.temporal.rho", self.rho, 0.0, 1.0, hi_open=True)


@dataclass(frozen=True)
class Effects:
    """Non-Gaussian effects, applied after the Gaussian noise (not part of Σ_true).

    range_limit: metres from the ego; farther points are invisible.
    occlusion: agents (boxes) hide the points behind them, seen from the ego origin.
    miss_prob0 / miss_prob1: an element is missed with probability
        clip(miss_prob0 + miss_prob1·d, 0, 1), d = range of its nearest visible point (m).
    truncation_prob: probability that an element is cut to a random contiguous sub-range
        keeping at least `truncation_min_fraction` of its points.
    false_positive_rate: expected number of false-positive proposals per frame (Poisson).
    class_confusion: either a probability p (relabel to a uniformly random other class with
        probability p) or a 4 × 4 row-stochastic matrix P[true, observed].
    """

    range_limit: float = 100.0
    occlusion: bool = False
    miss_prob0: float = 0.0
    miss_prob1: float = 0.0
    truncation_prob: float = 0.0
    truncation_min_fraction: float = 0.3
    false_positive_rate: float = 0.0
    class_confusion: Any = 0.0

    def __post_init__(self) -> None:
        check_range("noise.effects.range_limit", self.range_limit, 0.0, 10_000.0, lo_open=True)
        check_range("noise.effects.miss_prob0", self.miss_prob0, 0.0, 1.0)
        check_range("noise.effects.miss_prob1", self.miss_prob1, 0.0, 1.0)
        check_range("noise.effects.truncation_prob", self.truncation_prob, 0.0, 1.0)
        check_range(
            "noise.effects.truncation_min_fraction",
            self.truncation_min_fraction,
            0.0,
            1.0,
            lo_open=True,
        )
        check_range("noise.effects.false_positive_rate", self.false_positive_rate, 0.0, 100.0)
        object.__setattr__(self, "class_confusion", _confusion(self.class_confusion))

    def confusion_matrix(self) -> np.ndarray:
        """(4, 4) float64 row-stochastic P[true, observed]."""
        c = self.class_confusion
        if isinstance(c, float):
            off = c / (NUM_CLASSES - 1)
            return np.full((NUM_CLASSES, NUM_CLASSES), off) + (1.0 - c - off) * np.eye(NUM_CLASSES)
        return np.array(c, dtype=np.float64)


def _confusion(value: Any) -> float | tuple[tuple[float, ...], ...]:
    key = "noise.effects.class_confusion"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        check_range(key, float(value), 0.0, 1.0)
        return float(value)
    if not isinstance(value, (list, tuple)) or len(value) != NUM_CLASSES:
        raise ConfigError(
            f"{key} must be a probability or a {NUM_CLASSES} x {NUM_CLASSES} matrix, got {value!r}"
        )
    rows = []
    for i, row in enumerate(value):
        if not isinstance(row, (list, tuple)) or len(row) != NUM_CLASSES:
            raise ConfigError(f"{key}[{i}] must have {NUM_CLASSES} entries, got {row!r}")
        for j, p in enumerate(row):
            if isinstance(p, bool) or not isinstance(p, (int, float)):
                raise ConfigError(f"{key}[{i}][{j}] must be a number, got {p!r}")
            check_range(f"{key}[{i}][{j}]", float(p), 0.0, 1.0)
        if abs(sum(row) - 1.0) > 1e-6:
            raise ConfigError(f"{key}[{i}] must sum to 1 (a row-stochastic matrix), got {sum(row)}")
        rows.append(tuple(float(p) for p in row))
    return tuple(rows)


@dataclass(frozen=True)
class NoiseConfig:
    """The whole noise profile: Gaussian components 1–4 plus the non-Gaussian effects.

    An empty [noise] table gives white noise plus along-line noise (ℓ = 10 m, growing with
    range), without rigid error, temporal correlation or non-Gaussian effects; the preset
    scenarios spell every component out.
    """

    white: WhiteNoise = field(default_factory=WhiteNoise)
    along_line: AlongLineNoise = field(default_factory=AlongLineNoise)
    rigid: RigidNoise = field(default_factory=RigidNoise)
    temporal: TemporalNoise = field(default_factory=TemporalNoise)
    effects: Effects = field(default_factory=Effects)

    @property
    def rho(self) -> float:
        """The AR(1) coefficient per frame, 0 when temporal correlation is off."""
        return self.temporal.rho if self.temporal.enabled else 0.0

    def rigid_cov(self) -> np.ndarray:
        """(3, 3) covariance S of (yaw rad, x m, y m); zero when the component is off."""
        r = self.rigid
        if not r.enabled:
            return np.zeros((3, 3))
        return np.diag([r.sigma_yaw**2, r.sigma_x**2, r.sigma_y**2])


__all__ = [
    "AlongLineNoise",
    "Effects",
    "NoiseConfig",
    "RigidNoise",
    "TemporalNoise",
    "WhiteNoise",
]
