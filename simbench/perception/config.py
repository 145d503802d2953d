"""The `[noise]` table of a scenario: frozen, validated configuration of the corruptor.

Parse with ``from_dict(NoiseConfig, scenario.noise, "noise")``. Every component has an
``enabled`` switch; a disabled component contributes nothing whatever its amplitudes.
Out-of-range values raise `ConfigError` naming the key, e.g. ``noise.along_line.length_scale``.
The tables added later (``[noise.vary]``, ``[noise.cue]``) are left out of the resolved config
while disabled, so datasets made before them keep their fingerprint.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from simbench.config import ADDED_FIELD, check_choice, check_range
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


def _interval(key: str, value: Any, lo: float, hi: float) -> tuple[float, float] | None:
    """`value` as a validated [a, b] with lo <= a <= b <= hi, or None."""
    if value is None:
        return None
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ConfigError(f"{key} must be an array [low, high], got {value!r}")
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{key}[{i}] must be a number, got {v!r}")
        check_range(f"{key}[{i}]", float(v), lo, hi)
    a, b = float(value[0]), float(value[1])
    if a > b:
        raise ConfigError(f"{key} = [{a:g}, {b:g}] must be [low, high] with low <= high")
    return a, b


@dataclass(frozen=True)
class VaryNoise:
    """Component 5, varied conditions: the noise law itself is drawn per scene (``per =
    "scene"``) or per world element (``per = "element"``, every piece of one road element
    shares its law, false positives draw their own), from the scene's noise generator.

    A law is (amplitude, ℓ, σ_w, miss_prob0), see `simbench.perception.law`:
    amplitude: a factor on the along-line amplitudes σ_t(d) and σ_n(d) (all four
        coefficients), log-normal with median `amplitude_median` and log-σ
        `amplitude_log_sigma` before it is truncated to [amplitude_min, amplitude_max] (so
        the median of the draws moves towards the farther bound; log-σ 0: fixed at the
        median).
    length_scale: [low, high] metres, ℓ of the along-line field drawn from
        `length_scale_law` ("uniform" or "log-uniform", the latter with low > 0) over it;
        then set to exactly 0 (iid points) with probability `length_scale_zero`. Not given:
        `noise.along_line.length_scale` (still zeroed with that probability).
    white_sigma: [low, high] metres, σ_w drawn uniformly (not given: `noise.white.sigma`).
    miss_prob0: [low, high], the range-independent miss probability drawn uniformly (not
        given: `noise.effects.miss_prob0`); `effects.miss_prob1` is kept.
    The rigid error and the temporal ρ do not vary. Σ_true stays exact per element for the
    law it was drawn under; the law is recorded in the data (`Observation.law`), never in
    the sensor raster.
    """

    enabled: bool = False
    per: Literal["scene", "element"] = "scene"
    amplitude_median: float = 1.0
    amplitude_log_sigma: float = 0.5
    amplitude_min: float = 0.5
    amplitude_max: float = 3.0
    length_scale: tuple[float, float] | None = None
    length_scale_law: Literal["uniform", "log-uniform"] = "uniform"
    length_scale_zero: float = 0.0
    white_sigma: tuple[float, float] | None = None
    miss_prob0: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        k = "noise.vary"
        check_choice(f"{k}.per", self.per, ("scene", "element"))
        check_range(f"{k}.amplitude_median", self.amplitude_median, 0.0, 100.0, lo_open=True)
        check_range(f"{k}.amplitude_log_sigma", self.amplitude_log_sigma, 0.0, 5.0)
        check_range(f"{k}.amplitude_min", self.amplitude_min, 0.0, 100.0, lo_open=True)
        check_range(f"{k}.amplitude_max", self.amplitude_max, 0.0, 100.0, lo_open=True)
        if not self.amplitude_min <= self.amplitude_median <= self.amplitude_max:
            raise ConfigError(
                f"{k}.amplitude_median = {self.amplitude_median:g} must lie in [amplitude_min, "
                f"amplitude_max] = [{self.amplitude_min:g}, {self.amplitude_max:g}]"
            )
        ell = _interval(f"{k}.length_scale", self.length_scale, 0.0, 10_000.0)
        check_choice(f"{k}.length_scale_law", self.length_scale_law, ("uniform", "log-uniform"))
        if ell is not None and self.length_scale_law == "log-uniform" and ell[0] <= 0.0:
            raise ConfigError(
                f"{k}.length_scale = [{ell[0]:g}, {ell[1]:g}] needs low > 0 for "
                "length_scale_law = 'log-uniform' (length_scale_zero gives ℓ = 0)"
            )
        check_range(f"{k}.length_scale_zero", self.length_scale_zero, 0.0, 1.0)
        white = _interval(f"{k}.white_sigma", self.white_sigma, 0.0, 100.0)
        miss = _interval(f"{k}.miss_prob0", self.miss_prob0, 0.0, 1.0)
        object.__setattr__(self, "length_scale", ell)
        object.__setattr__(self, "white_sigma", white)
        object.__setattr__(self, "miss_prob0", miss)

    @property
    def varies_amplitude(self) -> bool:
        return self.amplitude_log_sigma > 0.0 or self.amplitude_median != 1.0

    @property
    def varies_length_scale(self) -> bool:
        return self.length_scale is not None or self.length_scale_zero > 0.0


@dataclass(frozen=True)
class SensorCue:
    """The sensor's return strength, an extra raster channel (`simbench.perception.raster`).

    Per point i of an element, strength_i = min(1, reference_sigma / s_i) with s_i the RMS
    per-coordinate spread of the element's own noise there (white + along-line under its
    drawn law: s_i² = σ_w² + (σ_t(d_i)² + σ_n(d_i)²)·amplitude² / 2, metres), so it falls with
    range and with the conditions, as the evidence of a real sensor does; the rigid pose error
    is not in it (a sensor does not see its own calibration error). 1 where s_i = 0.
    reference_sigma: metres, the spread that still reads as full strength.
    """

    enabled: bool = False
    reference_sigma: float = 0.05

    def __post_init__(self) -> None:
        check_range("noise.cue.reference_sigma", self.reference_sigma, 0.0, 100.0, lo_open=True)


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
    """The whole noise profile: Gaussian components 1–4, the varied conditions (5), the
    non-Gaussian effects and the sensor's cue channel.

    An empty [noise] table gives white noise plus along-line noise (ℓ = 10 m, growing with
    range), without rigid error, temporal correlation or non-Gaussian effects; the preset
    scenarios spell every component out.
    """

    white: WhiteNoise = field(default_factory=WhiteNoise)
    along_line: AlongLineNoise = field(default_factory=AlongLineNoise)
    rigid: RigidNoise = field(default_factory=RigidNoise)
    temporal: TemporalNoise = field(default_factory=TemporalNoise)
    effects: Effects = field(default_factory=Effects)
    vary: VaryNoise = field(default_factory=VaryNoise, metadata=ADDED_FIELD)
    cue: SensorCue = field(default_factory=SensorCue, metadata=ADDED_FIELD)

    def __post_init__(self) -> None:
        v = self.vary
        if not v.enabled:
            return
        if v.varies_amplitude and not self.along_line.enabled:
            raise ConfigError(
                "noise.vary.amplitude_* scales the along-line noise, which is off "
                "(noise.along_line.enabled = false); set noise.vary.amplitude_log_sigma = 0"
            )
        if v.varies_length_scale and not self.along_line.enabled:
            raise ConfigError(
                "noise.vary.length_scale varies ℓ of the along-line noise, which is off "
                "(noise.along_line.enabled = false)"
            )
        if v.white_sigma is not None and not self.white.enabled:
            raise ConfigError(
                "noise.vary.white_sigma varies the white noise, which is off "
                "(noise.white.enabled = false)"
            )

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
    "SensorCue",
    "TemporalNoise",
    "VaryNoise",
    "WhiteNoise",
]
