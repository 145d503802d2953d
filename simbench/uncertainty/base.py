"""The interface shared by every uncertainty head: a distribution over one flattened polyline.

A polyline of N points is flattened as (x1, y1, …, xN, yN), so an element's mean has
``dim = 2N`` entries (metres, ego frame). A distribution object holds a batch of elements with
batch shape ``...`` (any number of leading dims) and offers

- ``mean``: (..., 2N) m;
- ``log_prob(x)``: (...) nats, x (..., 2N) broadcast against the batch (extra leading dims,
  e.g. a sample dim, are allowed);
- ``mahalanobis_sq(x)``, ``inv_quad(r)``, ``log_det()``: the Gaussian pieces rᵀΣ⁻¹r (unitless)
  and log|Σ| (log m^{2·2N}) used by the calibration metrics;
- ``sample(n, generator)``: (n, ..., 2N) m, reparameterised (gradients flow to the parameters);
- ``marginals()``: per-point 2×2 covariances (..., N, 2, 2) m²;
- ``features(rank)``: predictor features per point (..., N, 4 + 2R) =
  [μx, μy, σ²x, σ²y, l_x (R), l_y (R)], zero-padded where the head has no low-rank factor;
- ``covariance()``: the dense (..., 2N, 2N) covariance in m² (for tests and small cases).

Heads are built from raw network outputs with ``from_raw(raw, dim, rank=..., kappa=...)``,
where ``raw`` has ``num_params(dim, rank)`` entries per element: the mean first (2N entries,
unconstrained) followed by the head's own parameters (see each head's docstring).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import ClassVar, Self

import torch

from simbench.errors import ConfigError, SimbenchError
from simbench.uncertainty.validation import broadcast_shape, check_finite, check_tensor

LOG_2PI = math.log(2.0 * math.pi)

#: κ as accepted by the heads: a float or a tensor broadcastable to the batch shape.
KappaLike = float | torch.Tensor


class UnsupportedByHeadError(SimbenchError):
    """An operation that the head does not define (e.g. a covariance for the ``det`` head)."""


class PolylineDistribution(ABC):
    """Abstract base of the six uncertainty heads; subclasses are frozen dataclasses.

    Subclasses set ``name`` (the registry name) and hold at least ``mean: (..., 2N)``.
    """

    name: ClassVar[str]
    #: Floor that ``from_raw`` adds to variances (m²) or scales (m) unless given `floor`.
    default_floor: ClassVar[float] = 0.0
    #: What the floor bounds: "variance" (m², iid-gauss and lrpd) or "scale" (m, the others).
    floor_unit: ClassVar[str] = "scale"
    mean: torch.Tensor

    # ------------------------------------------------------------------ shape helpers
    @property
    def dim(self) -> int:
        """2N, the number of flattened coordinates per element."""
        return int(self.mean.shape[-1])

    @property
    def num_points(self) -> int:
        """N, the number of points per polyline."""
        return self.dim // 2

    @property
    def rank(self) -> int:
        """R, the number of low-rank factor columns (0 for heads without a factor)."""
        return 0

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The leading dims ``...`` of the batch of elements."""
        return tuple(self.mean.shape[:-1])

    @property
    def dtype(self) -> torch.dtype:
        return self.mean.dtype

    @property
    def device(self) -> torch.device:
        return self.mean.device

    # ------------------------------------------------------------------ construction
    @classmethod
    @abstractmethod
    def num_params(cls, dim: int, rank: int = 0) -> int:
        """Raw network outputs per element for a polyline of `dim` = 2N coordinates."""

    @classmethod
    def from_raw(
        cls,
        raw: torch.Tensor,
        dim: int,
        *,
        rank: int = 0,
        kappa: float | torch.Tensor = 1.0,
        floor: float | None = None,
    ) -> Self:
        """Build the head from raw outputs `raw` (..., num_params(dim, rank)).

        `rank` and `kappa` are used by ``lrpd`` only (other heads accept and ignore them, so a
        mapper can call every head the same way); `floor` overrides the head's default floor
        (``default_floor``) on variances (m²) or scales (m). The layout of the head's own
        parameters after the mean is documented by its ``_from_params``.
        """
        raw = cls._split_raw(raw, dim, rank)
        cls._check_raw(raw)
        floor = cls.default_floor if floor is None else floor
        return cls._from_params(raw[..., :dim], raw[..., dim:], rank, kappa, floor)

    @classmethod
    @abstractmethod
    def _from_params(
        cls, mean: torch.Tensor, params: torch.Tensor, rank: int, kappa: KappaLike, floor: float
    ) -> Self:
        """Build from the mean (..., 2N) m and the head's raw parameters (..., num_params − 2N)."""

    @classmethod
    def _split_raw(cls, raw: torch.Tensor, dim: int, rank: int) -> torch.Tensor:
        """Check `raw` (..., num_params(dim, rank)) and return it."""
        expected = cls.num_params(dim, rank)
        raw = check_tensor(cls.name, "raw", raw)
        if raw.shape[-1] != expected:
            raise ConfigError(
                f"{cls.name}: raw has last dimension {raw.shape[-1]}, expected "
                f"num_params(dim={dim}, rank={rank}) = {expected}"
            )
        return raw

    @classmethod
    def _check_raw(cls, raw: torch.Tensor) -> None:
        """Reject non-finite raw outputs before any transform hides them."""
        check_finite(cls.name, "raw", raw)

    # ------------------------------------------------------------------ density
    @abstractmethod
    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """Log density at x (..., 2N) m, in nats; shape broadcast(x.shape[:-1], batch_shape)."""

    @abstractmethod
    def log_det(self) -> torch.Tensor:
        """log|Σ| of each element, (...); Σ in m²."""

    @abstractmethod
    def inv_quad(self, r: torch.Tensor) -> torch.Tensor:
        """rᵀΣ⁻¹r for residuals r (..., 2N) m broadcast against the batch; unitless."""

    def log_det_and_inv_quad(self, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(log|Σ| (...), rᵀΣ⁻¹r (broadcast shape)) in one pass where the head can share work."""
        return self.log_det(), self.inv_quad(r)

    def mahalanobis_sq(self, x: torch.Tensor) -> torch.Tensor:
        """Squared Mahalanobis distance (x − μ)ᵀΣ⁻¹(x − μ), shape broadcast with the batch."""
        return self.inv_quad(self.residual(x))

    def residual(self, x: torch.Tensor) -> torch.Tensor:
        """x − μ after checking that x (..., 2N) is a float tensor broadcastable to the batch."""
        x = check_tensor(self.name, "x", x)
        if x.dtype != self.dtype or x.device != self.device:
            raise ConfigError(
                f"{self.name}: x has dtype {x.dtype} on {x.device}, expected {self.dtype} on "
                f"{self.device}"
            )
        if x.shape[-1] != self.dim:
            raise ConfigError(
                f"{self.name}: x has last dimension {x.shape[-1]}, expected dim = 2N = {self.dim}"
            )
        try:
            broadcast_shape(tuple(x.shape), tuple(self.mean.shape))
        except ValueError:
            raise ConfigError(
                f"{self.name}: x with shape {tuple(x.shape)} does not broadcast against the "
                f"batch mean shape {tuple(self.mean.shape)}"
            ) from None
        return x - self.mean

    def _gaussian_log_prob(self, x: torch.Tensor) -> torch.Tensor:
        log_det, quad = self.log_det_and_inv_quad(self.residual(x))
        return -0.5 * (self.dim * LOG_2PI + log_det + quad)

    # ------------------------------------------------------------------ sampling
    @abstractmethod
    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """`n` reparameterised samples, (n, ..., 2N) m, drawn with `generator` only."""

    def _normal(self, n: int, generator: torch.Generator, *tail: int) -> torch.Tensor:
        """Standard normal noise (n, ..., *tail) drawn from `generator` (checked)."""
        self._check_sample_args(n, generator)
        shape = (n, *self.batch_shape, *tail)
        return torch.randn(shape, generator=generator, dtype=self.dtype, device=self.device)

    def _check_sample_args(self, n: int, generator: torch.Generator) -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"{self.name}: sample n must be a positive integer, got {n!r}")
        if not isinstance(generator, torch.Generator):
            raise ConfigError(
                f"{self.name}: sample generator must be a torch.Generator, got "
                f"{type(generator).__name__}"
            )
        if torch.device(generator.device).type != self.device.type:
            raise ConfigError(
                f"{self.name}: sample generator is on {generator.device}, parameters are on "
                f"{self.device}"
            )

    # ------------------------------------------------------------------ summaries
    @abstractmethod
    def marginals(self) -> torch.Tensor:
        """Per-point 2×2 covariance blocks of Σ, (..., N, 2, 2) m²."""

    @abstractmethod
    def covariance(self) -> torch.Tensor:
        """Dense Σ, (..., 2N, 2N) m². O(N²) memory: for tests and small cases."""

    def features(self, rank: int | None = None) -> torch.Tensor:
        """Predictor features per point, (..., N, 4 + 2R), R = `rank` (default: the head's).

        Columns: μx, μy (m), σ²x, σ²y (m², the diagonal of the per-point marginal), then the
        low-rank rows l_x, l_y (R each, m), zero for heads without a factor.
        """
        rank = self._feature_rank(rank)
        var = torch.diagonal(self.marginals(), dim1=-2, dim2=-1)
        return self._assemble_features(var.reshape(self.mean.shape), None, rank)

    def _feature_rank(self, rank: int | None) -> int:
        if rank is None:
            return self.rank
        if isinstance(rank, bool) or not isinstance(rank, int) or rank < self.rank:
            raise ConfigError(
                f"{self.name}: features rank must be an integer >= the head's rank "
                f"{self.rank}, got {rank!r}"
            )
        return rank

    def _assemble_features(
        self, var: torch.Tensor, rows: torch.Tensor | None, rank: int
    ) -> torch.Tensor:
        """Stack [μ, var, l_x, l_y] per point, zero-padding l_x and l_y to `rank` columns.

        var: (..., 2N) m²; rows: (..., 2N, R') m (row 2i is l_x of point i, row 2i+1 its l_y)
        or None for heads without a factor.
        """
        n = self.num_points
        lead = (*self.batch_shape, n)
        parts = [self.mean.reshape(*lead, 2), var.reshape(*lead, 2)]
        if rows is None:
            parts.append(self.mean.new_zeros(*lead, 2 * rank))
        else:
            have = rows.shape[-1]
            pairs = rows.reshape(*lead, 2, have)
            if rank > have:
                pairs = torch.cat([pairs, pairs.new_zeros(*lead, 2, rank - have)], dim=-1)
            parts.append(pairs.reshape(*lead, 2 * rank))
        return torch.cat(parts, dim=-1)
