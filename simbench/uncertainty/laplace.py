"""``iid-laplace``: an independent Laplace distribution per coordinate (Gu et al. 2024).

density: Π_j exp(−|x_j − μ_j| / b_j) / (2 b_j), scale b > 0 in m, variance 2b² in m².

The Gaussian summaries (``log_det``, ``inv_quad``, ``mahalanobis_sq``, ``covariance``,
``marginals``, features) use the moment-matched covariance diag(2b²); the χ²(2N) coverage
reference of `simbench.metrics.calibration` is therefore only approximate for this head.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Self

import torch

from simbench.uncertainty.base import KappaLike, PolylineDistribution
from simbench.uncertainty.heads import HEADS
from simbench.uncertainty.transforms import SCALE_FLOOR, positive
from simbench.uncertainty.validation import check_dim, check_elementwise_positive, check_rank

LOG_2 = math.log(2.0)


@HEADS.register("iid-laplace")
@dataclass(frozen=True, eq=False)
class IIDLaplace(PolylineDistribution):
    """Independent Laplace coordinates.

    Attributes:
        mean: (..., 2N) m, flattened (x1, y1, …, xN, yN).
        scale: (..., 2N) m, Laplace scale b > 0 per coordinate.
        validate: check the arguments at construction.
    """

    name: ClassVar[str] = "iid-laplace"
    default_floor: ClassVar[float] = SCALE_FLOOR
    mean: torch.Tensor
    scale: torch.Tensor
    validate: bool = True

    def __post_init__(self) -> None:
        if self.validate:
            check_elementwise_positive(self.name, "scale", self.scale, self.mean)

    @classmethod
    def num_params(cls, dim: int, rank: int = 0) -> int:
        """4N: mean (2N) then raw scales (2N)."""
        check_rank(cls.name, rank, check_dim(cls.name, dim))
        return 2 * dim

    @classmethod
    def _from_params(
        cls, mean: torch.Tensor, params: torch.Tensor, rank: int, kappa: KappaLike, floor: float
    ) -> Self:
        """params (..., 2N) = s, b = softplus(s) + floor (default 1e-3 m)."""
        return cls(mean=mean, scale=positive(params, floor))

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """Σ_j −log(2 b_j) − |x_j − μ_j| / b_j in nats, shape broadcast with the batch."""
        r = self.residual(x)
        return -(r.abs() / self.scale).sum(-1) - (LOG_2 + self.scale.log()).sum(-1)

    def variance(self) -> torch.Tensor:
        """2b², (..., 2N) m²."""
        return 2.0 * self.scale.square()

    def log_det(self) -> torch.Tensor:
        """log|diag(2b²)|, (...)."""
        return (LOG_2 + 2.0 * self.scale.log()).sum(-1)

    def inv_quad(self, r: torch.Tensor) -> torch.Tensor:
        """Σ_j r_j² / (2 b_j²) under the moment-matched covariance."""
        return (r.square() / self.variance()).sum(-1)

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """Inverse-CDF samples μ − b·sign(u)·log(1 − |u|), u ~ U(−1, 1); (n, ..., 2N) m."""
        self._check_sample_args(n, generator)
        shape = (n, *self.mean.shape)
        u = torch.rand(shape, generator=generator, dtype=self.dtype, device=self.device)
        eps = torch.finfo(self.dtype).eps
        u = (2.0 * u - 1.0).clamp_min(eps - 1.0)  # in (−1, 1): log1p stays finite
        return self.mean - self.scale * u.sign() * torch.log1p(-u.abs())

    def marginals(self) -> torch.Tensor:
        """diag(2b²_x, 2b²_y) per point, (..., N, 2, 2) m²."""
        return torch.diag_embed(self.variance().reshape(*self.batch_shape, self.num_points, 2))

    def covariance(self) -> torch.Tensor:
        """diag(2b²), (..., 2N, 2N) m²."""
        return torch.diag_embed(self.variance())
